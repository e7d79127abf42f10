"""The CAN encoder counter card emulator."""
