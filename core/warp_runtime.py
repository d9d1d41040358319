"""warp-lang, imported and initialised quietly in one place for the modules that compile BVH
kernels (core.query, core.scan.distance, core.train.render) and before anny initialises it."""


def load_warp():
    """The initialised `warp` module (wp.init is idempotent)."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING  # no start-up banner or module-load lines on stdout
    wp.init()
    return wp
