"""A long frame stream (the bench's ~9k-row run of the default plant): the effect search goes on after
a library effect took a located structure (pipeline step 5a), so the effects that structure hid are
found too. Slow (about a minute of CPU): ``pytest -m slow``."""

import pytest

from tdscr_ctrl.bench.calibration import MODEL, _stream_data
from tdscr_ctrl.calibration import calibrate
from tdscr_ctrl.description import load_description


@pytest.mark.slow
def test_the_stream_finds_every_effect_of_the_default_plant():
    plant, data = _stream_data(seed=1)
    assert len(data) > 8000
    res = calibrate(data, load_description(MODEL))
    truth = {(e.name, e.segment) for e in plant.config.truth.effects}
    found = {(e.name, e.segment) for e in res.effects if e.name != "unexplained"}
    assert found == truth, (found, truth)
    first = res.data_info.get("library_before_map")
    if first is not None:  # the search went on after the library took the structure
        assert "search_continued" in first
    assert res.after.pos_mae_mm < 0.2 * res.before.pos_mae_mm
