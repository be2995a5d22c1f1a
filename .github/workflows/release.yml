# A release on a tag vX.Y.Z: the sdist and manylinux wheels, checked by twine, then published
# to PyPI (trusted publishing: the PyPI project must name this repository and workflow).
# The version has one source, eaip_torch/__init__.py (__version__), which the build reads; the
# tag must equal it. Locally, `make release` builds and checks the same files into dist/.
name: release

on:
  push:
    tags: ["v*"]

jobs:
  sdist:
    runs-on: ubuntu-latest
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.12"
      - run: python -m pip install build twine
      - run: python -m build --sdist --outdir dist .
      - name: The tag is the package's version
        run: |
          want="dist/eaip_torch-${GITHUB_REF_NAME#v}.tar.gz"
          test -f "$want" || { echo "tag $GITHUB_REF_NAME, but built: $(ls dist)"; exit 1; }
      - run: python -m twine check --strict dist/*
      - uses: actions/upload-artifact@v4
        with:
          name: sdist
          path: dist/*.tar.gz

  wheels:
    runs-on: ubuntu-latest
    steps:
      - uses: actions/checkout@v4
      # manylinux wheels with the compiled DTW loop (eaip_torch/_dtw.c); elsewhere pip builds
      # the sdist, which installs without a C compiler too (the loop then runs in torch/numpy)
      - uses: pypa/cibuildwheel@v2.22.0
        env:
          CIBW_BUILD: "cp310-* cp311-* cp312-* cp313-*"
          CIBW_SKIP: "*-musllinux_*"
          CIBW_ARCHS_LINUX: x86_64
        with:
          output-dir: dist
      - run: python -m pip install twine && python -m twine check --strict dist/*
      - uses: actions/upload-artifact@v4
        with:
          name: wheels
          path: dist/*.whl

  publish:
    needs: [sdist, wheels]
    runs-on: ubuntu-latest
    environment: pypi
    permissions:
      id-token: write
    steps:
      - uses: actions/download-artifact@v4
        with:
          path: dist
          merge-multiple: true
      - uses: pypa/gh-action-pypi-publish@release/v1
