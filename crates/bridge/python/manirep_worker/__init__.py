"""manirep's simulator worker: one environment per process, driven by manirep over a pipe."""


def package_versions(*names):
    """The installed versions of `names` (those installed), for an environment's description."""
    import importlib.metadata as md

    out = {}
    for name in names:
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            pass
    return out
