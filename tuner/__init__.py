"""ocptune.tuner — see ARCHITECTURE.md."""
