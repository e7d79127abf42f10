"""The PLC peer: the PLC program and its S7 and Modbus servers."""
