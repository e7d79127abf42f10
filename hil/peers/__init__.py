"""tmrctl."""
