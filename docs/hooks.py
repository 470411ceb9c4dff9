"""mkdocs hook of docs/mkdocs.yml: the site's pages are the Markdown files of docs/ at their repository paths.

mkdocs refuses a ``docs_dir`` that is the folder holding ``mkdocs.yml``, so ``docs_dir`` is ``docs/reference/`` and
this hook replaces the pages mkdocs found there with every ``*.md`` under ``docs/``, named by its path below
``docs/`` (``docs/guide.md`` is ``guide.md``, ``docs/results/index.md`` is ``results/index.md``,
``docs/reference/models.md`` is ``reference/models.md``). The example scripts and figures (``docs/examples/*.py``,
``*.png``) are added as plain files. So a relative link between two pages resolves the same in the repository and in the site, and mkdocs
checks every one of them (``--strict``).
"""

import re
from pathlib import Path

from mkdocs.structure.files import File, Files


def on_files(files: Files, config) -> Files:
    root = Path(config.config_file_path).parent
    site = Path(config.site_dir).resolve()
    for found in [f for f in files if f.is_documentation_page()]:  # docs_dir's pages, added again below
        files.remove(found)
    paths = [*root.rglob("*.md"), *(root / "examples").glob("*.py"), *(root / "examples").glob("*.png")]
    for path in sorted(paths):
        if site in path.resolve().parents:  # a site built inside docs/
            continue
        files.append(File(path.relative_to(root).as_posix(), str(root), config.site_dir, config.use_directory_urls))
    return files


try:  # the griffe extension of docs/mkdocs.yml (mkdocstrings loads this file again for it)
    from griffe import Extension
except ImportError:  # pragma: no cover - griffe comes with mkdocstrings[python]
    Extension = object


class ShapeBrackets(Extension):
    """Docstrings write shapes and options in brackets: ``[steps+1][n]`` is two dimensions and
    ``[--out DIR] [--resume DIR]`` two options, not Markdown reference links.

    Escape a bracket that follows a closing one (with at most one space between) so that Markdown, and
    autorefs, which would look for an object named ``n``, leave it as text. torchclf's docstrings use no
    reference links or cross-references of that form."""

    def on_instance(self, *, obj, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = re.sub(r"\](\s?)\[", r"]\1\\[", obj.docstring.value)
