"""Closed-loop control of the actuator (paper Sec. 5, design.md 5b): the sliding-mode pressure controller
(smc.py), the PI pressure baseline and the chamber-length PIDs (pid.py) in the Fig. 1 cascade (cascade.py),
their Ziegler-Nichols tuning (tuning.py), the paper's references (references.py), step and path metrics
(metrics.py), and closed loops against the estimator's model as the plant (simulation.py)."""
