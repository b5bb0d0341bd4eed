"""prvbench analysis room."""
