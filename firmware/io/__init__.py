"""The loop's outside interfaces: the telemetry wire format and publisher, the operator control
socket.
"""
