"""The ZED-F9P emulator: NMEA on a pty, UBX configuration, RTCM3 base and NTRIP caster."""
