"""Every file of the bad-input corpus, through the Python API and the command line.

Each gives a `DiffPhongError` subclass naming the file and the problem; the CLI prints one line
`diffphong: error: ...` (checked at the file-descriptor level, so a C library printing to stderr
counts too), exits with 2 and writes no output. Unusual but valid images (one, two or four
channels, 16 bits) are read as RGB and fitted.
"""

import os
import pathlib
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

import diffphong as dp
import fitting
from diffphong._cli import main

from corpus.make_corpus import HUGE_IMAGES, IMAGES, MESHES, ODD_IMAGES, SCENES, SIZE, good_scene_text

TRUTH = dict(ra=0.3, rd=0.6, rs=0.5, h=12.0)  # good.toml's material


@pytest.fixture(scope="session")
def corpus(tmp_path_factory) -> pathlib.Path:
    from corpus.make_corpus import make_corpus

    return make_corpus(tmp_path_factory.mktemp("corpus"))


@pytest.fixture(scope="session")
def good(corpus):
    return dp.load_scene(corpus / "good.toml")


def _names(cases):
    return [c.name for c in cases]


def assert_names(message: str, bad) -> None:
    assert bad.name in message, message
    assert any(w in message.lower() for w in bad.words), f"expected one of {bad.words}: {message}"


def one_error_line(capfd) -> str:
    out, err = capfd.readouterr()
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("diffphong: error: "), err
    assert "Traceback" not in err and out == "", (out, err)
    return lines[0]


@pytest.mark.parametrize("bad", MESHES, ids=_names(MESHES))
def test_bad_mesh(corpus, tmp_path, capfd, bad):
    with pytest.raises(dp.MeshError) as info:
        dp.load_mesh(corpus / bad.name)
    assert_names(str(info.value), bad)

    scene = tmp_path / "scene.toml"
    scene.write_text(good_scene_text(mesh=(corpus / bad.name).as_posix()))
    out = tmp_path / "out.exr"
    assert main(["render", str(scene), "-o", str(out)]) == 2
    line = one_error_line(capfd)
    assert_names(line, bad)
    assert str(scene) in line and not out.exists()


@pytest.mark.parametrize("bad", IMAGES, ids=_names(IMAGES))
def test_bad_image(corpus, good, tmp_path, capfd, bad):
    path = corpus / bad.name
    with pytest.raises(dp.ImageError) as info:
        dp.read_image(path)
    assert_names(str(info.value), bad)
    for target in (str(path), path):
        with pytest.raises(dp.ImageError) as info:
            fitting.fit(target, good.scene, model="gray")
        assert_names(str(info.value), bad)

    out = tmp_path / "fit.json"
    assert main(["fit", str(path), "--scene", str(corpus / "good.toml"), "--json", str(out)]) == 2
    assert_names(one_error_line(capfd), bad)
    assert not out.exists()
    # The same file as a mask.
    assert main(["fit", str(corpus / "target.exr"), "--scene", str(corpus / "good.toml"), "--mask", str(path)]) == 2
    assert_names(one_error_line(capfd), bad)


@pytest.mark.parametrize("bad", SCENES, ids=_names(SCENES))
def test_bad_scene(corpus, tmp_path, capfd, bad):
    path = corpus / bad.name
    with pytest.raises(dp.SceneFileError) as info:
        dp.load_scene(path)
    assert str(info.value).startswith(str(path))
    assert_names(str(info.value), bad)

    out = tmp_path / "out.exr"
    assert main(["render", str(path), "-o", str(out)]) == 2
    assert_names(one_error_line(capfd), bad)
    assert main(["fit", str(corpus / "target.exr"), "--scene", str(path), "--render", str(out)]) == 2
    assert_names(one_error_line(capfd), bad)
    assert not out.exists()


def test_huge_size_flags_are_refused(corpus, tmp_path, capfd):
    out = tmp_path / "out.exr"
    assert main(["render", str(corpus / "good.toml"), "-o", str(out), "--width", "100000", "--height", "100000"]) == 2
    assert "--width/--height" in one_error_line(capfd) and not out.exists()


def test_debug_shows_the_traceback(corpus):
    bad = corpus / "truncated.png"
    with pytest.raises(dp.ImageError, match="truncated.png"):
        main(["--debug", "fit", str(bad), "--scene", str(corpus / "good.toml")])


@pytest.mark.parametrize("odd", ODD_IMAGES, ids=_names(ODD_IMAGES))
def test_odd_images_are_read_as_rgb_and_fitted(corpus, good, odd):
    info = dp.read_image_info(corpus / odd.name)
    assert info.image.shape == (SIZE, SIZE, 3) and info.image.dtype == np.float32
    assert np.array_equal(info.image[..., :1].repeat(3, axis=-1), info.image)
    assert info.alpha == ("alpha" in odd.name or "rgba" in odd.name)
    gray = np.load(corpus / "target-gray.npy")
    if info.ldr:  # within half a code value of the sRGB encoding
        tol = 0.6 / (255 if info.bits == 8 else 65535)
        srgb = np.clip(dp.linear_to_srgb(gray), 0, 1)
        np.testing.assert_allclose(dp.linear_to_srgb(info.image[..., 0]), srgb, atol=tol)
    else:
        np.testing.assert_allclose(info.image[..., 0], gray, rtol=1e-3 if info.bits == 16 else 1e-6)

    result = fitting.fit(str(corpus / odd.name), good.scene, model="gray")
    assert result.success, result.message
    rtol = 1e-5 if info.bits == 32 else 1e-2  # float32 EXR, or 8/16-bit codes and half floats
    for name, value in TRUTH.items():
        assert result.params[name] == pytest.approx(value, rel=rtol), (name, result.params)


def test_cli_fits_odd_targets_and_masks(corpus, tmp_path, capsys):
    out = tmp_path / "fit.json"
    code = main(["fit", str(corpus / "gray-alpha.png"), "--scene", str(corpus / "good.toml"),
                 "--mask", str(corpus / "rgba.png"), "--json", str(out)])
    assert code == 0, capsys.readouterr()
    assert out.exists() and "success" in out.read_text()


def test_huge_headers_stay_within_bounded_memory(corpus):
    """In a child with its address space capped 1 GiB above what it uses after start-up."""
    code = """
import resource, sys, pathlib
import jax, jax.numpy as jnp
import diffphong as dp

jnp.zeros(1).block_until_ready()  # start the runtime before the cap
size = int(open("/proc/self/statm").read().split()[0]) * resource.getpagesize()
limit = size + 2**30
resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
folder = pathlib.Path(sys.argv[1])
for name in sys.argv[2:]:
    read = dp.load_scene if name.endswith(".toml") else dp.read_image if name[-3:] in ("png", "exr") else dp.load_mesh
    try:
        read(folder / name)
    except dp.DiffPhongError as e:
        print("rejected", name, "|", " ".join(str(e).split()))
    else:
        print("ACCEPTED", name)
"""
    names = [*HUGE_IMAGES, "huge-count.ply", "huge-count.stl", "huge-camera.toml"]
    result = subprocess.run([sys.executable, "-c", code, str(corpus), *names], capture_output=True, text=True,
                            timeout=120, check=False)
    assert result.returncode == 0, result.stderr[-2000:]
    lines = result.stdout.splitlines()
    assert [ln.split()[:2] for ln in lines] == [["rejected", n] for n in names], result.stdout


def test_stderr_comes_back_after_concurrent_reads(corpus, capfd):
    def read(name):
        try:
            return dp.read_image(corpus / name).shape
        except dp.ImageError:
            return None

    with ThreadPoolExecutor(8) as pool:
        shapes = list(pool.map(read, ["truncated.png", "target.png", "garbage.png", "rgba.png"] * 16))
    assert shapes.count(None) == 32
    os.write(2, b"still here\n")
    assert capfd.readouterr().err == "still here\n"
