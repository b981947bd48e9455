"""Vehicle interactor tier: the intersection world, experience selection, the VI daemon."""
