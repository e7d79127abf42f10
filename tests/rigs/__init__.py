"""Test rigs: the PLC rig and the service rig."""
