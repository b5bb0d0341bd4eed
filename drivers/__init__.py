"""prvbench drivers room."""
