"""Hardware abstraction: one contract per device kind, backends chosen by URL."""
