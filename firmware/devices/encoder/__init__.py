"""The CAN encoder counter card: its frames and the python-can adapter."""
