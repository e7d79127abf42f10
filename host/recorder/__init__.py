"""The recorder: telemetry to MCAP, its taps and its disk limits."""
