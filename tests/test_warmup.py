"""The warm-up: every part runs real work through the kernels; bad job counts are refused."""

import pytest

from bonescaffold.cli import main
from bonescaffold.warmup import PARTS, warm_up


@pytest.mark.parametrize("name", list(PARTS))
def test_each_part_runs(name):
    PARTS[name]()  # compiled already by make's warm-up: this checks the part still runs


def test_bad_jobs_refused(capsys):
    with pytest.raises(ValueError, match="jobs"):
        warm_up(0)
    assert main(["warmup", "--jobs", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--jobs" in err and len(err.splitlines()) == 1
