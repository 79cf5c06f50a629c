"""Inverse kinematics (in-plane, 3-D, out of reach) and a recorded closed loop to two IK poses."""
import tdscr_ctrl as td

model = td.load_model()  # models/paper_prototype.toml, improved
near = td.solve_ik(model, x_mm=20.0, phi_deg=30.0)
far = td.solve_ik(model, x_mm=-15.0, phi_deg=-20.0)
spatial = td.solve_ik(model, position_mm=(0.0, 15.0, 75.0), direction=(0.0, 0.34, 0.94))
print(f"3-D target: q = {spatial.q_mm.round(3)} mm, rot = {spatial.rot_deg:.1f} deg, ins = {spatial.ins_mm:.2f} mm")
try:
    td.solve_ik(model, x_mm=80.0, phi_deg=10.0)  # beyond the 72.6 mm catheter
except td.UnreachableError as e:
    print(f"out of reach; the closest pose: x = {e.closest.x_mm:.2f} mm, phi = {e.closest.phi_deg:.2f} deg")

plan = td.plan(model, [near, far], settle_s=2.0)  # from rest to each, dwell 2 s, back
res = td.closed_loop(model, plan, plant=td.load_plant("models/plants/default.toml", seed=7), logs="logs")
for (x, phi), ex, ep in zip(plan.task.poses, res.pose_position_error_mm, res.pose_heading_error_deg):
    print(f"pose x = {x:g} mm, phi = {phi:g} deg: true tip {ex:.3f} mm, {ep:.3f} deg off")
print("\n".join(res.lines()))
