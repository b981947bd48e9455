"""Shared code every DUCF tier imports: config, wire messages, keys, policy, Zenoh helpers."""
