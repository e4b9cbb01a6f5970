"""Training: the config tree (`config`), the jitted program (`program`), the host loop
(`runner`), the on-device replay (`replay`), checkpoints (`checkpoint`), run logs (`logs`)
and the persistent compilation cache (`compile_cache`)."""
