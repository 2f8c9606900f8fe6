"""Test-only helpers (not shipped): a small renderer of synthetic captures."""
