"""The running system: config, simulator, MAVLink link, mission, web API and 3D view."""
