"""G-code: the line parser, the interpreter (modal state, the command registry) and arcs."""
