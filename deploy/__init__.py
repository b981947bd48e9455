"""The composition root: the `ducf` command, the local launcher, Docker and router configs."""
