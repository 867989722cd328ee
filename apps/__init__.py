"""Command-line programs behind the ``wbp`` console script (installed as ``wbp.apps``)."""
