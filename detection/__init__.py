"""Sylvan detection."""
