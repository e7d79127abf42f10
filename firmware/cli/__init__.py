"""Command-line tools that run on the robot: ctl, commission, probe gnss, config check, shared
argument types.
"""
