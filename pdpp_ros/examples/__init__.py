"""Example programs that ship with the package (their sources live in ``examples/`` at the
repository root; the modules here link to them, so the console scripts find them)."""
