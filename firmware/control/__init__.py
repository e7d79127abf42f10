"""The control law: robot model (eqs 1-8), references, pose estimator, slip observer, the
kinematic and speed-loop controllers, the chained controller and the one control step.
"""
