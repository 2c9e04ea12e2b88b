"""The Minigrid environment, its batched twin and their shared rendering."""
