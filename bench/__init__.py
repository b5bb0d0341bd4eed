"""prvbench bench room."""
