"""`collect`'s locks (sim/collect.py): what a killed collect left is cleared, a running one's kept."""


def test_what_a_killed_collect_left_is_cleared_but_a_running_ones_locks_are_kept(tmp_path):
    from filelock import FileLock

    from sim.collect import LOCKS, sweep_stale

    stale_lock = tmp_path / LOCKS / "open_drawer" / "index_000003.lock"
    stale_lock.parent.mkdir(parents=True)
    stale_lock.touch()  # nobody holds it: its collect was killed
    stale_tmp = tmp_path / "open_drawer" / ".seed_010003.k2j4.tmp"  # a retry seed of index 3, half written
    orphan_tmp = tmp_path / "turn_tap" / ".seed_000004_v1.a8b7.tmp"  # a partner's, with no lock file at all
    held_lock = tmp_path / LOCKS / "open_drawer" / "index_000005.lock"
    held_tmp = tmp_path / "open_drawer" / ".seed_000005.zz11.tmp"
    for folder in (stale_tmp, orphan_tmp, held_tmp):
        folder.mkdir(parents=True)
    with FileLock(held_lock):  # a live collect is recording index 5
        assert sweep_stale(tmp_path) == 2
        assert held_tmp.exists()
    assert not stale_tmp.exists() and not orphan_tmp.exists()
    assert stale_lock.exists()  # an unheld lock file is no lock; removing it could let two writers in
    assert sweep_stale(tmp_path) == 1  # once nobody holds it, index 5's unfinished folder goes too
    assert sweep_stale(tmp_path) == 0
