import os

import pytest

from rl_core.logging import read_json, save_figure, write_json, write_text


def test_atomic_writers_replace_whole_files_and_keep_the_old_one_when_a_write_fails(tmp_path):
    path = str(tmp_path / "new" / "folder" / "report.md")
    write_text(path, "first\n")
    write_text(path, "second\n")
    assert open(path).read() == "second\n"
    write_json(str(tmp_path / "r.json"), {"a": [1, 2]})
    assert read_json(str(tmp_path / "r.json")) == {"a": [1, 2]}
    assert read_json(str(tmp_path / "missing.json"), default=None) is None

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    png = str(tmp_path / "curves.png")
    save_figure(fig, png)
    old = open(png, "rb").read()
    assert old[:8] == b"\x89PNG\r\n\x1a\n"

    class Broken:  # a figure whose rendering dies half-way
        def savefig(self, fname, dpi=None):
            with open(fname, "wb") as f:
                f.write(b"half a pi")
            raise RuntimeError("renderer died")
    with pytest.raises(RuntimeError, match="renderer died"):
        save_figure(Broken(), png)
    assert open(png, "rb").read() == old  # the finished plot of before is still there
    plt.close(fig)
    # no temporary file is left beside them, not even the failed one
    assert sorted(os.listdir(tmp_path / "new" / "folder")) == ["report.md"]
    assert sorted(os.listdir(tmp_path)) == ["curves.png", "new", "r.json"]
