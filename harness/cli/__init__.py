"""The ``harness`` command: the one floor that imports click. Every command parses its options
here and calls a function of a lower floor."""
