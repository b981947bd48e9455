"""Vehicle interactor tier: the intersection world and its pure parts (geometry, fleet, cyber lane,
rule, physics, metrics), experience selection, the VI daemon."""
