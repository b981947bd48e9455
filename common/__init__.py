"""Shared code the DUCF tiers import: config, keys, wire messages and codec, validation, policy, Zenoh
helpers, daemon runtime. What only the vehicle interactor uses (the world's geometry, fleet, cyber
lane, rule and metrics) lives in vehicle_interactor/."""
