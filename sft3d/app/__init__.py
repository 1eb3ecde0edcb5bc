"""The application layer: the workflows the commands run, as library functions that return data.

``project`` resolves the global options into a ``Pipeline``; one module per workflow (``runs``: run,
status, inspect, commit, gc; ``pseudolabels``, ``synth``, ``compare``, ``evaluation``, ``export``,
``view``, ``simulate``). Nothing here prints: the CLI does.
"""
