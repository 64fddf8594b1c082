"""``python -m cocktail.report PATH``: summary.md / summary.csv over every run under PATH."""

from cocktail.report.aggregate import main

main()
