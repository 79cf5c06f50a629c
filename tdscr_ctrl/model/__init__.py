"""Symbolic CasADi cell model: tension propagation, cell geometry, the catheter chain, effects."""

from .catheter import VARIANTS, CatheterModel, ParamLayout, Variant, build_model, param_layout

__all__ = ["VARIANTS", "CatheterModel", "ParamLayout", "Variant", "build_model", "param_layout"]
