import json

from click.testing import CliRunner
from PIL import Image

from acapkit import shards
from acapkit.cli import main


def test_the_quick_start_runs_end_to_end(tmp_path):
    out = tmp_path / "demo"
    result = CliRunner().invoke(main, ["demo", "--out", str(out)])
    assert result.exit_code == 0, result.output
    ds = shards.open_shards(str(out / "shards"))
    assert len(ds) == 6 and ds.manifest["category"] == "SynChair"
    summary = json.loads((out / "shards" / "summary.json").read_text())
    assert summary["shapes_written"] == 6 and summary["parts_registered"] == 0  # SynChair: template topology
    image = Image.open(out / "shapes.png")
    assert image.size[0] > 600 and (out / "part" / "demo.png").exists()
    assert len(list((out / "decoded").glob("*.obj"))) > 6
    assert CliRunner().invoke(main, ["demo", "--out", str(out), "--quiet"]).output == ""
