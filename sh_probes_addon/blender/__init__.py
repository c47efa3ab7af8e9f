"""Blender glue: properties, operators, panels, render orchestration, node groups. Keep it thin."""
