"""The ground floor: what every other floor may use and which itself uses nothing of the
project: errors, canonical JSON, input files read safely, temporaries, safe path parts, the
cache root, the registry of named factories, and the on-disk memos."""
