"""Reading runs: the paper's tables and plots, their statistics and breakdowns, ``show``,
``view`` and SQL over run folders."""
