"""Build the notebooks from their sources (`notebooks/src/*.py`, cells split at
`# %%` lines, `# %% [markdown]` for text): `python notebooks/src/build.py`.
The .py files are what is reviewed; the .ipynb files are what users open."""

import pathlib

import nbformat

HERE = pathlib.Path(__file__).resolve().parent


def cells(text: str):
    chunks = text.split("# %%")
    for chunk in chunks[1:]:
        head, _, body = chunk.partition("\n")
        if head.strip() == "[markdown]":
            lines = [ln[2:] if ln.startswith("# ") else ln.lstrip("#") for ln in body.strip().splitlines()]
            yield nbformat.v4.new_markdown_cell("\n".join(lines))
        else:
            yield nbformat.v4.new_code_cell(body.strip())


def main():
    for src in sorted(HERE.glob("[0-9]*.py")):
        nb = nbformat.v4.new_notebook(cells=list(cells(src.read_text())))
        nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
        nbformat.write(nb, HERE.parent / f"{src.stem}.ipynb")


if __name__ == "__main__":
    main()
