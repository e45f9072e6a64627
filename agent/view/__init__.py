"""The Rerun view of one bin: what it draws, how it is fed, and where it goes."""
