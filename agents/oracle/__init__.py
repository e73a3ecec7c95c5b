"""The oracle agent (privileged: it follows the reference paths)."""
