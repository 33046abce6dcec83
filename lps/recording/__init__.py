"""MCAP recording, reading, replay and offline reprocessing."""
