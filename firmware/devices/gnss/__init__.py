"""The GNSS receiver: NMEA/UBX reader, solution quality, geodesy, UBX configuration, RTCM3
framing, NTRIP client and the field companion.
"""
