"""MkDocs hook: the notebooks live in notebooks/ at the repository root (where they are
written, executed and tested); this adds them to the site as pages notebooks/*.ipynb, which
mkdocs-jupyter renders with their committed outputs (mkdocs.yml: execute: false)."""
from pathlib import Path

from mkdocs.plugins import event_priority
from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[1]


@event_priority(100)  # before mkdocs-jupyter's on_files, which wraps the notebook files
def on_files(files, config):
    for nb in sorted((ROOT / "notebooks").glob("*.ipynb")):
        files.append(File(f"notebooks/{nb.name}", src_dir=str(ROOT), dest_dir=config["site_dir"],
                          use_directory_urls=config["use_directory_urls"]))
    return files
