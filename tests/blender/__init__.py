"""Checks that run Debian's Blender (headless) on the project's files."""
