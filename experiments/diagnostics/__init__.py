"""Diagnostics of the saucepan_to_hob BC result (see saucepan_bc.md)."""
