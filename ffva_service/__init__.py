"""FFVA controller service."""
