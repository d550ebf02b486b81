"""Closed-loop driving in the synthetic town: the car, the policy in the loop,
the scripted safety driver and the paper's intervention metrics (docs/drive.md)."""
