"""ocptune.storage — see ARCHITECTURE.md."""
