"""Closed-loop driving in the synthetic town: the car, and (to come) the policy in the loop,
the scripted safety driver and the paper's intervention metrics (docs/drive.md)."""
