"""The documentation: runnable pages run, pictures exist, every page is in the nav, and the
README's commands are the documented ones.

A page opts in to being run with an HTML comment near its top: `<!-- test: run -->` (run
in the default suite) or `<!-- test: run slow -->` (run with `-m slow`). Its python blocks
are executed in order, in one namespace, in a temporary working folder, by the same
functions that `experiments/docs_figures.py` uses to draw the tutorials' pictures. The
mkdocs build (`mkdocs build --strict`, in CI) checks links and the nav too; these tests
catch the same mistakes in a second, without building the site.

A page whose code is all exercised by other tests of the default suite may be run with
the slow ones instead (`ELSEWHERE` below, with the tests that do): its code is mostly
eager calls, each of which compiles every operation it makes on its own. Every page's
code is still checked in the default suite without running it: the blocks parse, and
every `flowjax` name they use exists and takes the arguments they pass
(`test_page_code_uses_the_api_as_it_is`).
"""

import ast
import importlib.util
import inspect
import re
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"


def _load_docs_figures():
    path = ROOT / "experiments" / "docs_figures.py"
    spec = importlib.util.spec_from_file_location("_experiment_docs_figures", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


docs_figures = _load_docs_figures()

PAGES = sorted(p for p in DOCS.rglob("*.md") if "_griffe" not in p.parts)
TUTORIALS = sorted((DOCS / "tutorials").glob("*.md"))

# Pages marked `<!-- test: run -->` that run with the slow tests all the same, and the
# default-suite tests that exercise what their code does.
ELSEWHERE = {
    # A superposition evaluated and its divergence (test_algebra_and_errors,
    # test_field_properties, test_point_primitives), `sample` on a grid
    # (test_algebra_and_errors::test_sample_shapes_and_chunks), a spline flow
    # (test_spline_flow), keyframed weights and motions (test_keyframes,
    # test_advect), and gradients of a scene's parameters (test_keyframes,
    # test_field_properties).
    "getting-started.md",
}


def _code_pages():
    # Every tutorial with code (an index without code is not a program), and any other
    # page that opts in (getting-started does).
    opted_in = [p for p in PAGES if docs_figures.page_mode(p)[0] != "none"]
    return [p for p in sorted({*TUTORIALS, *opted_in}) if docs_figures.python_blocks(p)]


def _page_params():
    params = []
    for page in _code_pages():
        mode, _ = docs_figures.page_mode(page)
        slow = mode == "run slow" or str(page.relative_to(DOCS)) in ELSEWHERE
        marks = [pytest.mark.slow] if slow else []
        params.append(pytest.param(page, id=str(page.relative_to(DOCS)), marks=marks))
    return params


@pytest.fixture(autouse=True)
def close_figures():
    # Pages may draw with pyplot; figures left open would pile up across pages.
    yield
    import matplotlib.pyplot as plt

    plt.close("all")


@pytest.mark.parametrize("page", _page_params())
def test_page_runs(page, tmp_path):
    mode, reason = docs_figures.page_mode(page)
    if mode == "skip":
        pytest.skip(f"{page.name} asks not to be run: {reason or 'no reason given'}")
    if mode == "none":
        pytest.skip(f"{page.name} has no `<!-- test: run -->` marker")
    blocks = docs_figures.python_blocks(page)
    assert blocks, f"{page.name} opts in to being run but has no ```python blocks"
    docs_figures.run_page(page, tmp_path)
    # Every picture of the page that its own code draws was drawn.
    drawn = {p.name for p in tmp_path.rglob("*.png")}
    for name in _images(page):
        if name in _drawn_by_code(page):
            assert name in drawn, f"{page.name}: its code did not write {name}"


def _flowjax_uses(code: str):
    """Each `flowjax.a.b` a block refers to, with the call made of it if it is called:
    `(dotted name, ast.Call or None)`."""
    tree = ast.parse(code)
    calls = {id(n.func): n for n in ast.walk(tree) if isinstance(n, ast.Call)}
    for node in ast.walk(tree):
        if not isinstance(node, ast.Attribute):
            continue
        parts, inner = [node.attr], node.value
        while isinstance(inner, ast.Attribute):
            parts.append(inner.attr)
            inner = inner.value
        if isinstance(inner, ast.Name) and inner.id == "flowjax":
            yield ".".join(reversed(parts)), calls.get(id(node))


@pytest.mark.parametrize("page", _code_pages(), ids=lambda p: str(p.relative_to(DOCS)))
def test_page_code_uses_the_api_as_it_is(page):
    # What breaks a page when the library changes, found without running it (running is
    # test_page_runs): a name that is gone, or arguments its callable no longer takes.
    import flowjax

    for i, code in enumerate(docs_figures.python_blocks(page), start=1):
        where = f"{page.name} (python block {i})"
        for name, call in _flowjax_uses(code):
            obj = flowjax
            for part in name.split("."):
                assert hasattr(obj, part), f"{where}: flowjax.{name} does not exist"
                obj = getattr(obj, part)
            if call is None or not callable(obj):
                continue
            if any(isinstance(a, ast.Starred) for a in call.args) or any(
                k.arg is None for k in call.keywords
            ):
                continue  # *args or **kwargs: not known without running
            try:
                signature = inspect.signature(obj)
            except (TypeError, ValueError):
                continue
            try:
                signature.bind(*call.args, **{k.arg: k.value for k in call.keywords})
            except TypeError as e:
                raise AssertionError(f"{where}: flowjax.{name}{signature}: {e}") from None


def test_marker_parsing(tmp_path):
    page = tmp_path / "page.md"
    cases = {
        "# T\n\n<!-- test: run -->\n": ("run", ""),
        "# T\n<!--test: run slow-->\n": ("run slow", ""),
        "# T\n<!-- test: skip needs a GPU -->\n": ("skip", "needs a GPU"),
        "# T\n\nno marker\n": ("none", ""),
    }
    for text, expected in cases.items():
        page.write_text(text)
        assert docs_figures.page_mode(page) == expected, text
    page.write_text("a\n```python\nx = 1\n```\n\n```bash\nls\n```\n```python\ny = x + 1\n```\n")
    assert docs_figures.python_blocks(page) == ["x = 1\n", "y = x + 1\n"]


def test_run_page_shares_a_namespace_and_reports_the_block(tmp_path):
    page, work = tmp_path / "page.md", tmp_path / "work"
    work.mkdir()
    page.write_text(
        "```python\nfrom pathlib import Path\nx = 2\n```\ntext\n"
        "```python\nPath('out.txt').write_text(str(x * 21))\n```\n"
    )
    namespace = docs_figures.run_page(page, work)
    assert namespace["x"] == 2
    assert (work / "out.txt").read_text() == "42"
    assert Path.cwd() != work  # the working folder is restored
    page.write_text("```python\nx = 1\n```\n```python\nraise RuntimeError('boom')\n```\n")
    with pytest.raises(RuntimeError, match="boom") as info:
        docs_figures.run_page(page, work)
    assert "page.md (python block 2)" in str(info.getrepr())


_IMAGE = re.compile(r"!\[[^\]]*\]\(([^)\s]+\.png)\)")


def _images(page: Path) -> list[str]:
    """The names of the PNGs in docs/images that `page` shows."""
    names = []
    for target in _IMAGE.findall(page.read_text()):
        resolved = (page.parent / target).resolve()
        assert resolved.parent == (DOCS / "images").resolve(), (
            f"{page.name}: picture {target} is not in docs/images"
        )
        names.append(resolved.name)
    return names


def _drawn_by_code(page: Path) -> set[str]:
    code = "\n".join(docs_figures.python_blocks(page))
    return set(re.findall(r"[\"']([\w.-]+\.png)[\"']", code))


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(DOCS)))
def test_pictures_exist_and_are_small(page):
    for name in _images(page):
        path = DOCS / "images" / name
        assert path.is_file(), f"{page.relative_to(DOCS)} shows {name}, which does not exist"
        assert path.stat().st_size < 200_000, f"{name} is {path.stat().st_size} bytes"


def _nav_pages(entries) -> list[str]:
    out = []
    for entry in entries:
        if isinstance(entry, str):
            out.append(entry)
        elif isinstance(entry, dict):
            for value in entry.values():
                out += [value] if isinstance(value, str) else _nav_pages(value)
    return out


def _config() -> dict:
    # mkdocs.yml may hold `!!python/name:` tags, which safe_load refuses; the nav never does.
    class Loader(yaml.SafeLoader):
        pass

    Loader.add_multi_constructor("tag:yaml.org,2002:python/", lambda loader, suffix, node: None)
    return yaml.load((ROOT / "mkdocs.yml").read_text(), Loader=Loader)


def _nav() -> list[str]:
    return _nav_pages(_config()["nav"])


def test_every_page_is_in_the_nav_and_every_nav_entry_exists():
    nav = _nav()
    on_disk = {str(p.relative_to(DOCS)) for p in PAGES}
    assert sorted(on_disk - set(nav)) == [], "pages missing from the nav in mkdocs.yml"
    assert sorted(set(nav) - on_disk) == [], "nav entries in mkdocs.yml with no page"
    assert len(nav) == len(set(nav)), "a page is in the nav twice"


def test_nav_has_the_documented_sections():
    titles = [next(iter(e)) if isinstance(e, dict) else e for e in _config()["nav"]]
    for title in ("Overview", "Getting started", "Concepts", "Tutorials", "Guides"):
        assert title in titles
    for title in ("Thesis map", "Experiments", "API"):
        assert title in titles
    assert titles.index("Tutorials") < titles.index("Guides") < titles.index("API")


def _bash_blocks(path: Path) -> list[str]:
    return [b.strip() for b in re.findall(r"^```bash\n(.*?)^```", path.read_text(), re.S | re.M)]


def test_readme_commands_are_the_documented_ones():
    readme = _bash_blocks(ROOT / "README.md")[:2]
    assert len(readme) == 2
    assert _bash_blocks(DOCS / "getting-started.md")[:2] == readme
    assert _bash_blocks(DOCS / "index.md")[:2] == readme


@pytest.mark.slow
def test_docs_figures_draw_every_concepts_picture(tmp_path):
    written = {p.name for p in docs_figures.concept_figures(tmp_path)}
    assert set(_images(DOCS / "concepts.md")) <= written
    for name in written:
        assert (tmp_path / name).stat().st_size < 150_000, name
