"""Worked examples of bringing your own system to difftune-torch (see docs/tutorials/your-own-system.md)."""
