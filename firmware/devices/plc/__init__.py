"""The S7-1200 PLC: its data blocks (one contract) and the S7 and Modbus TCP adapters."""
