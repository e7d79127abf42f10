"""Safety: the supervisor's state machine and rules, the controlled stop, device health and
commissioning.
"""
