"""Sylvan mission."""
