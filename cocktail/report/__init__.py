"""Reports: one run's tables (:mod:`~cocktail.report.tables`) and figures (:mod:`~cocktail.report.figures`), and the
aggregation over runs (:mod:`~cocktail.report.aggregate`, ``python -m cocktail.report PATH``)."""
