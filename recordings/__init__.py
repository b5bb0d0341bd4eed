"""prvbench recordings room."""
