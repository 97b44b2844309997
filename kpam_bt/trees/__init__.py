"""One tree builder a task (and its variants), registered by name."""
