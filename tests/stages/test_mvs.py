"""The MVS stage's configuration helpers."""


def test_zncc_window_grows_with_the_upsampling_to_the_mvs_size():
    from rigdata import config
    from rigdata.stages.mvs import scaled_window

    cfg = config.build(None)["mvs"]
    assert cfg.zncc_window == 5
    got = {u: scaled_window(cfg, u).zncc_window for u in (0.75, 1.0, 1.5, 2.25, 3.0)}
    assert got == {0.75: 5, 1.0: 5, 1.5: 7, 2.25: 11, 3.0: 15}
    sad = config.build(None, ["mvs.cost=sad"])["mvs"]
    assert scaled_window(sad, 3.0) is sad
