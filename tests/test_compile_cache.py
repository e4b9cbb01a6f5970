"""The CLIs' persistent compilation cache: where it goes, and how to turn it off."""

import jax

from jaxuav.training import compile_cache


def _restore(previous):
    jax.config.update("jax_compilation_cache_dir", previous[0])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", previous[1])


def test_explicit_dir_wins_and_off_disables(tmp_path, monkeypatch):
    previous = (jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs)
    try:
        target = tmp_path / "ci-cache"
        monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(target))
        monkeypatch.delenv("JAXUAV_COMPILE_CACHE", raising=False)
        assert compile_cache.enable() == str(target)
        assert target.is_dir()
        assert jax.config.jax_compilation_cache_dir == str(target)
        assert jax.config.jax_persistent_cache_min_compile_time_secs == 1.0

        monkeypatch.setenv("JAXUAV_COMPILE_CACHE", "off")
        jax.config.update("jax_compilation_cache_dir", previous[0])
        assert compile_cache.enable() is None
        assert jax.config.jax_compilation_cache_dir == previous[0]
    finally:
        _restore(previous)


def test_default_dir_follows_xdg(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert compile_cache.default_dir() == tmp_path / "jaxuav" / "xla"
