"""warp-lang, imported and initialised quietly in one place for the modules that compile BVH
kernels (core.query, core.scan.distance, core.train.render)."""


def load_warp():
    """The initialised `warp` module (wp.init is idempotent)."""
    import warp as wp

    wp.config.quiet = True
    wp.init()
    return wp
