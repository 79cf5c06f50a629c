"""Quickstart: the tendons for a tip pose, then a closed loop to it on the simulated plant."""
import tdscr_ctrl as td

model = td.load_model("models/paper_prototype.toml")  # the paper's prototype, improved friction model
ik = td.solve_ik(model, x_mm=20.0, phi_deg=30.0)  # raises td.UnreachableError (.closest) when out of reach
print(f"IK: q = {ik.q_mm.round(4)} mm -> tip x = {ik.x_mm:.3f} mm, phi = {ik.phi_deg:.3f} deg")

plan = td.plan(model, [ik], settle_s=1.5)  # from rest to the pose, dwell 1.5 s, back to rest
res = td.closed_loop(model, plan, record=False)  # MPC + Kalman filter on models/plants/default.toml
print(f"closed loop, true tip at the end of the dwell: {res.pose_position_error_mm[0]:.3f} mm, "
      f"{res.pose_heading_error_deg[0]:.3f} deg from the target")
