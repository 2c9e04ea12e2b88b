"""Attributes, the 162 tasks and the Boolean expression grammar."""
