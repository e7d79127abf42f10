"""Logs: the one MCAP writer and reader, log loading, schemas, simulator logs, CSV export."""
