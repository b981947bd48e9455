"""Edge trainer tier: the intersection's experience store, imitation trainer and Eq. 13 threshold."""
