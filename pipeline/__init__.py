"""Pure algorithms of the UAV-assisted exploration pipeline: arrays and dataclasses in and out."""
