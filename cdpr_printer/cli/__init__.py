"""The `cdpr-printer` command line: argument parsing and printing only; logic lives in the library."""
