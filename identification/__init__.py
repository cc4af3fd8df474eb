"""Numbers in, model out: excitation signals, frequency response, resonance and
two-mass model identification.

numpy and scipy only; imports nothing of :mod:`drivers` or :mod:`tuner`
(architecture rule).
"""
