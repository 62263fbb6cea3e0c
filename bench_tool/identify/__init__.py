"""The measured-data loop: read measurements, fit the plant, diagnose, report.

One job per module:

- ``measurement``: the measurement CSV v1 reader/writer;
- ``events``: a measured event -> operating point, drive pattern, sample map;
- ``model``: the named parameter vector <-> plant parameters and effects
  (bounds, priors and their sources; presets ``injector``, ``msl-solenoid``);
- ``evaluate``: many parameter sets x many events in few batch simulations;
- ``fit``: least squares (scipy.optimize.least_squares) with confidence
  intervals, identifiability;
- ``metrics``: pure error and residual statistics;
- ``assess``: the held-out before/after numbers;
- ``diagnose``: residual by phase, correlation with model states, whiteness,
  score tests;
- ``candidates``: fit and judge one candidate effect;
- ``pipeline``: the loop (fit, diagnose, add while it pays, assess);
- ``report``: Markdown, PNG plots, JSON;
- ``synth``: emulated recordings with an undeclared effect;
- ``lut``: the controller's base-value table from the corrected model and
  the closed-loop check;
- ``blas``: single-threaded dense linear algebra while fitting.
"""
