import json

from click.testing import CliRunner
from PIL import Image

from acapkit import shards
from acapkit.cli import main as acapkit_main
from dsgnet.cli import main


def test_the_quick_start_runs_end_to_end(tmp_path):
    """`dsgnet demo`: SynChair -> shards -> training -> reconstructed, generated, mixed, interpolated shapes."""
    out = tmp_path / "demo"
    result = CliRunner().invoke(main, ["demo", "--out", str(out), "--steps", "2"])
    assert result.exit_code == 0, result.output
    ds = shards.open_shards(str(out / "shards"))
    assert len(ds) == 6 and ds.manifest["category"] == "SynChair"
    summary = json.loads((out / "shards" / "summary.json").read_text())
    assert summary["shapes_written"] == 6 and summary["parts_registered"] == 0  # SynChair: template topology
    image = Image.open(out / "shapes.png")
    assert image.size[0] > 600 and (out / "part" / "demo.png").exists()
    assert len(list((out / "decoded").glob("*.obj"))) > 6
    assert [json.loads(line)["step"] for line in open(out / "run" / "metrics.jsonl")] == [1, 2]
    assert (out / "run" / "loss.png").exists()
    for name in ("reconstruct", "generate", "mix", "interpolate"):
        picture = Image.open(out / name / f"{name}.png")
        assert picture.size[0] > 500, name
        assert list((out / name).glob("*/shape.glb")), name
    assert "training: 2 steps" in result.output


def test_acapkit_demo_is_the_geometry_part_of_it():
    result = CliRunner().invoke(acapkit_main, ["demo", "--help"])
    assert result.exit_code == 0 and "SynChair" in result.output
