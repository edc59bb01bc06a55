"""MkDocs hook: files of the repository outside docs/ that the site shows.

* The notebooks live in notebooks/ at the repository root (where they are written, executed
  and tested); they are added as pages notebooks/*.ipynb, which mkdocs-jupyter renders with
  their committed outputs (mkdocs.yml: execute: false).
* The result figures live in benchmarks/results/ (with their MANIFEST.toml); every .png there
  is added as benchmarks/results/... of the site. The generated results pages link them
  as the repository lays them out (docs/results/x.md -> ../../benchmarks/results/...), so
  that the links work on a forge's file view too; on the site those pages sit one folder
  below the site root's benchmarks/, so the links lose one '../'.
"""
from pathlib import Path

from mkdocs.plugins import event_priority
from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[1]
REPO_LINK, SITE_LINK = "](../../benchmarks/results/", "](../benchmarks/results/"


@event_priority(100)  # before mkdocs-jupyter's on_files, which wraps the notebook files
def on_files(files, config):
    for nb in sorted((ROOT / "notebooks").glob("*.ipynb")):
        files.append(File(f"notebooks/{nb.name}", src_dir=str(ROOT), dest_dir=config["site_dir"],
                          use_directory_urls=config["use_directory_urls"]))
    for png in sorted((ROOT / "benchmarks" / "results").rglob("*.png")):
        files.append(File(png.relative_to(ROOT).as_posix(), src_dir=str(ROOT), dest_dir=config["site_dir"],
                          use_directory_urls=config["use_directory_urls"]))
    return files


def on_page_markdown(markdown, page, config, files):
    if page.file.src_uri.startswith("results/"):
        return markdown.replace(REPO_LINK, SITE_LINK)
    return markdown
