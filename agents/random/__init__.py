"""The random-walk sanity agent."""
