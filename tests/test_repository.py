"""Facts about the repository itself that keep a bare clone working."""
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Spelled in two halves so that this file does not find itself.
SHARED = "sha" + "red"
FORBIDDEN = ("../" + SHARED, "MOCA3D_" + "REFERENCE", f'"{SHARED}" / "reference"')


def _tracked_text_files() -> list[Path]:
    listed = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    paths = [ROOT / p for p in listed.decode().split("\0") if p]
    return [p for p in paths if p.is_file() and p.suffix in {".py", ".md", ".toml", ".yaml", ".yml", ".cfg", ""}]


def test_no_file_refers_to_the_shared_reference_folder():
    hits = []
    for path in _tracked_text_files():
        text = path.read_text(errors="replace")
        hits += [f"{path.relative_to(ROOT)}: {needle}" for needle in FORBIDDEN if needle in text]
    assert hits == [], "a bare clone has only what is tracked; copy what a test needs into tests/fixtures"


def test_every_fixture_a_test_reads_is_tracked():
    listed = subprocess.run(["git", "ls-files", "tests/fixtures"], cwd=ROOT, capture_output=True, text=True,
                            check=True).stdout.split()
    assert "tests/fixtures/README.md" in listed
    assert "tests/fixtures/backbones/sam2_tiny_original.pt" in listed
