def test_wilson_interval_known_values():
    import math

    from marl_edit.metrics import wilson_interval

    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and abs(hi - 0.1611) < 1e-4  # the textbook 0 / 20 upper bound
    lo, hi = wilson_interval(10, 20)
    assert abs(lo - 0.2993) < 1e-4 and abs(hi - 0.7007) < 1e-4
    assert all(math.isnan(x) for x in wilson_interval(0, 0))
