"""Figures. The only package that imports matplotlib (with the Agg backend), so the rest
of madg runs without a display: :mod:`madg.plotting.data` (data sets: the paper's
Fig. 2, Fig. 3 and episode animations), :mod:`madg.plotting.learn` (training runs) and
:mod:`madg.plotting.report`."""
