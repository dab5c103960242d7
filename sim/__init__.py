"""ocptune.sim — see ARCHITECTURE.md."""
