"""Identification (Procedure Step 0 and Step 3): recordings -> biofeedback and pedal sub-models.

* :mod:`identification.recording`: the recording CSV format, validation and segmentation;
* :mod:`identification.biofeedback_fit`: FOPDT/SOPDT fits with the delay estimated (CasADi, IPOPT);
* :mod:`identification.plant_fit`: the pedal plant ``J, b, k`` fit;
* :mod:`identification.identify`: one subject end to end (``workbench identify``);
* :mod:`identification.bank`: banks of representative sub-models (``workbench bank``);
* :mod:`identification.synthetic`: the seeded synthetic study bundled in ``data/``;
* :mod:`identification.baseline`: the same fits with scipy ``least_squares`` (cross-check, benchmark).
"""
