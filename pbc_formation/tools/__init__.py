"""Developer tools (documentation generators); nothing here is needed at run time."""
