"""Install pip into the running interpreter (a venv made with --without-pip) from pip's newest
wheel on PyPI, for systems whose Python lacks ensurepip (Debian and Ubuntu without
python3-venv). Standard library only; a wheel is a zip that pip can run from."""

import os
import re
import runpy
import sys
import tempfile
import urllib.request

INDEX = os.environ.get("MANIREP_PIP_INDEX", "https://pypi.org/simple/pip/")


def newest_wheel(html):
    pattern = r'href="([^"]+/(pip-(\d+)\.(\d+)(?:\.(\d+))?-py3-none-any\.whl))(?:#sha256=[0-9a-f]+)?"'
    found = re.findall(pattern, html)
    if not found:
        sys.exit(f"bootstrap_pip: no pip wheel listed at {INDEX}")
    url, name, *version = max(found, key=lambda w: tuple(int(x or 0) for x in w[2:5]))
    return url, name


def main():
    url, name = newest_wheel(urllib.request.urlopen(INDEX).read().decode())
    path = os.path.join(tempfile.mkdtemp(), name)
    urllib.request.urlretrieve(url, path)
    sys.path.insert(0, path)
    sys.argv = ["pip", "install", "--quiet", "--disable-pip-version-check", path]
    runpy.run_module("pip", run_name="__main__")


if __name__ == "__main__":
    main()
