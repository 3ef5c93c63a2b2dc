"""The digital twin of the platform, and the tools that print on it (simulate, circle test)."""
