"""Tip state estimation: the encoder-driven model fused with the (slow, late, noisy) camera
(docs/estimation.md).

- settings.py: :class:`FilterSettings` and their derivation (:func:`filter_settings_for`);
- kalman.py: the filter's algebra (anchors, exact multi-step transition, filterpy update);
- history.py: the buffered control steps a late camera sample is applied against;
- reversals.py: per-tendon friction directions, reversals in an unknown play, turns;
- adaptation.py: the noise adaptation (covariance matching);
- subcount.py: the optional sub-count encoder reading;
- model_pose.py: the model's pose at each encoder reading (compiled, warm-started);
- timebase.py: the camera's stamps checked against the encoders' motion;
- estimator.py: :class:`TipEstimator`, composing them.
"""

from .estimator import EstimatorCounts, Rejection, TipEstimator, prepare_between_steps
from .reversals import ReversalEvent
from .timebase import TimeBaseState
from .settings import (
    ENCODER_FIT_STEPS,
    FLIP_FRACTIONS,
    GATE_PROBABILITY,
    MODEL_ERROR_REST_TIME_S,
    RETIME_FRAMES,
    RETIME_PLAY_SHARE,
    REVERSAL_PLAY_MAX_MM,
    TURN_PLAY_FREE,
    TURN_WINDOW_S,
    FilterSettings,
    filter_settings_for,
    model_accuracy_sigma,
)

__all__ = [
    "ENCODER_FIT_STEPS", "FLIP_FRACTIONS", "GATE_PROBABILITY", "MODEL_ERROR_REST_TIME_S", "RETIME_FRAMES",
    "RETIME_PLAY_SHARE", "REVERSAL_PLAY_MAX_MM", "TURN_PLAY_FREE", "TURN_WINDOW_S", "EstimatorCounts",
    "FilterSettings", "Rejection", "ReversalEvent", "TimeBaseState", "TipEstimator", "filter_settings_for",
    "model_accuracy_sigma", "prepare_between_steps",
]
