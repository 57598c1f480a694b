"""The study's Omniglot CNN deployed onto cores behind `nmhw serve --backend ideal` gives the
same outputs as deployed onto local `ideal` cores."""

from __future__ import annotations

import pytest
import torch

from nmhw.deploy import deploy, load_chip
from nmhw.deploy.pipeline import core_seeds
from nmhw.errors import StateError

from .conftest import TOKEN, ServeProcess, thread_server


@pytest.fixture
def model_and_images(omniglot):
    return omniglot, torch.rand(25, 1, 28, 28, generator=torch.Generator().manual_seed(1))


def test_omniglot_on_remote_cores_equals_local_ideal(model_and_images, token_file, tmp_path):
    model, images = model_and_images
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the server runs one thread too: same kernels, same round-off
    server = ServeProcess(
        "--backend", "ideal", "--cores", "2", "--port", "0", token_file=token_file
    )
    try:
        local = deploy(model, backend="ideal", cores=2, calibration=images)
        config = {"url": server.url, "token_file": str(token_file), "timeout_s": 30.0}
        chip = deploy(model, backend="remote", cores=2, calibration=images, backend_config=config)
        assert [c.config.core for c in chip.cores] == [0, 1]  # two distinct hosted cores
        assert chip.mapping == local.mapping  # planned from the server's descriptions
        assert chip.stats()["devices_programmed"] == local.stats()["devices_programmed"] == 342_720
        with torch.no_grad():
            expected = local(images)
            assert torch.equal(chip(images), expected)
        # A saved remote chip holds the server's core states and no secret.
        chip.save(tmp_path / "chip.pt")
        assert token_file.read_text().strip().encode() not in (tmp_path / "chip.pt").read_bytes()
        for core in chip.cores:
            core.close()
        chip.close()
        # where to connect and the token are the caller's, never the file's
        connection = {"url": server.url, "token_file": str(token_file)}
        restored = load_chip(tmp_path / "chip.pt", model=model, backend_config=connection)
        with torch.no_grad():
            assert torch.equal(restored(images), expected)
        for core in restored.cores:
            core.close()
        restored.close()
    finally:
        server.kill()
        torch.set_num_threads(threads)


def test_pcm_behind_the_server_calibrates_and_runs_as_local_pcm(model_and_images):
    """Output gains are measured through the wire like on local cores: with the cores seeded
    alike, every gain and every output is the same."""
    model, images = model_and_images
    local = deploy(model, backend="pcm", cores=2, calibration=images, seed=3)
    with thread_server("pcm", seeds=core_seeds(3, 2)) as server:
        config = {"url": server.url, "token": TOKEN, "timeout_s": 30.0}
        chip = deploy(model, backend="remote", cores=2, calibration=images, backend_config=config)
        try:
            for a, b in zip(chip.cores, local.cores, strict=True):
                assert torch.equal(a.output_gain, b.output_gain)
            assert set(torch.cat([c.output_gain for c in chip.cores]).tolist()) != {1.0}
            with torch.no_grad():
                assert torch.equal(chip(images), local(images))
        finally:
            chip.close()
            local.close()


def test_a_fresh_session_makes_runs_against_a_long_lived_server_repeatable(model_and_images):
    """With ``fresh_session`` each run starts the hosted cores afresh from the client's seeds
    (sent in ``hello``): two runs against one server agree, and with a local pcm deployment of
    the same seed; without it, the second run finds the cores the first one left behind."""
    model, images = model_and_images

    def run(server, **session):
        config = {"url": server.url, "token": TOKEN, "timeout_s": 30.0, **session}
        chip = deploy(
            model, backend="remote", cores=2, calibration=images, seed=3, backend_config=config
        )
        try:
            with torch.no_grad():
                out = chip(images)
            chip.advance_time(86_400)  # what a client leaves behind: a day of drift
            return out
        finally:
            chip.close()

    local = deploy(model, backend="pcm", cores=2, calibration=images, seed=3)
    with torch.no_grad():
        expected = local(images)
    local.close()
    with thread_server("pcm", seeds=[11, 12]) as server:
        carried_on = [run(server), run(server)]
        fresh = [run(server, fresh_session=True), run(server, fresh_session=True)]
        assert [c.seed for c in server.hosted.cores] == core_seeds(3, 2)
    assert not torch.equal(carried_on[0], carried_on[1])
    assert torch.equal(fresh[0], fresh[1]) and torch.equal(fresh[0], expected)


def test_a_chip_deployed_with_a_token_saves_neither_it_nor_the_url(tmp_path):
    """Before: a token given as an option was written in plain text into the saved chip."""
    from nmhw.io import load_state

    model, x = torch.nn.Linear(30, 10), torch.rand(4, 30)
    with thread_server(cores=1) as server:
        config = {"url": server.url, "token": TOKEN, "timeout_s": 10.0}
        chip = deploy(model, backend="remote", cores=1, backend_config=config)
        expected = chip(x)
        chip.save(tmp_path / "chip.pt")
        saved = load_state(tmp_path / "chip.pt")
        assert TOKEN.encode() not in (tmp_path / "chip.pt").read_bytes()
        assert saved["backend_config"] == {"timeout_s": 10.0}
        assert saved["backend_options_not_saved"] == ["token", "url"]
        for core in chip.cores:
            core.close()
        with pytest.raises(StateError, match=r"may not choose \(token, url"):
            load_chip(tmp_path / "chip.pt", model=model)
        given = {"url": server.url, "token": TOKEN}
        restored = load_chip(tmp_path / "chip.pt", model=model, backend_config=given)
        assert torch.equal(restored(x), expected)
        for core in restored.cores:
            core.close()
