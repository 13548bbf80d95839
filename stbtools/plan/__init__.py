"""The plan stage: target selection, occupancy map, grasp candidates, IK, collision checking and
Z1 trajectories (planner.py), and the offline grasp evaluation (evaluate.py). See docs/plan.md."""
