"""The programs that compose the three packages: the controller (estimator + feedback law on zenoh),
the experiment runner, the demo, and the whole loop simulated in one process (``loopsim``).

The arrows run down: ``programs`` imports ``estimators``, ``bridges`` and ``tse_fb``; ``estimators``
and ``bridges`` import ``tse_fb``; ``tse_fb`` imports none of them, and nothing imports ``programs``
except the command line, which loads a program by name when it runs.
"""
