"""The embedded simulator: world geometry, sensors and vehicles, stepped on one clock."""
