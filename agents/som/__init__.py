"""The Set-of-Marks VLM baseline: numbered red markers on the views, a VLM picks one."""
