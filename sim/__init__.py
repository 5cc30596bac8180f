"""Sylvan sim."""
