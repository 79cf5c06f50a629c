"""Measured data -> calibrate -> follow an IK pose with the calibrated model (vs the filed one)."""
from pathlib import Path

import tdscr_ctrl as td

data = Path(__file__).parent / "data" / "excitation.csv"  # 80 settled poses of the default plant
filed = td.load_model("models/paper_prototype.toml")
cal = td.calibrate(data, filed, out="calibrated")  # writes calibrated/model.toml, report.json, report.md
print(f"held-out position MAE {cal.before.pos_mae_mm:.3f} -> {cal.after.pos_mae_mm:.3f} mm; effects found: "
      + ", ".join(e.name for e in cal.effects if e.name != "unexplained"))
calibrated = td.load_model("calibrated/model.toml")

for name, model in (("filed", filed), ("calibrated", calibrated)):  # Ipopt IK, MPC in the VM: no C to compile
    plan = td.plan(model, [td.solve_ik(model, x_mm=25.0, phi_deg=40.0, solver="ipopt")], settle_s=1.0)
    res = td.closed_loop(model, plan, plant=td.load_plant(seed=3), record=False, compile=False)
    pred = td.predict(model, data)  # what this model's camera would have seen on the data
    miss = abs(pred.x_mm - td.read_data(data).x_mm)
    print(f"{name:>10}: closed loop {res.pose_position_error_mm[0]:.3f} mm, {res.pose_heading_error_deg[0]:.3f} deg; "
          f"prediction of the data: mean |dx| {miss[miss == miss].mean():.3f} mm")
