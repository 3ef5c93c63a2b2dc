"""Configuration: machine.cfg (YAML with line numbers) into immutable SI objects, and back."""
