"""Sylvan mapping."""
