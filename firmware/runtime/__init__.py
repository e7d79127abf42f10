"""The robot-side service: the fixed-rate loop, its clocks and timing statistics, real-time
set-up, sd_notify, lockstep and the trajectory loader.
"""
