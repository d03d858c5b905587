"""Emulator services: one process each, talking only over Zenoh (see scc_net.emulator.service)."""
