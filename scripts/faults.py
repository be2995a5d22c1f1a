"""Eight faults a review found no test caught, applied one at a time to a working copy of the
package, with the reference tests run against each; every file is restored afterwards.

Usage: python scripts/faults.py [fault ...]   (prints, per fault, the tests that fail)
"""

import pathlib
import re
import subprocess
import sys

root = pathlib.Path(__file__).resolve().parents[1]
F = {
    "dtw_grad_no_diagonal": (
        "eaip_torch/phase.py",
        "p = torch.cat([row[..., :1], torch.minimum(row[..., 1:], row[..., :-1])], dim=-1)",
        "p = torch.cat([row[..., :1], row[..., 1:]], dim=-1)",
    ),
    "env_no_loo": (
        "eaip_torch/environment.py",
        "            nv = (loo**2).mean(0)",
        "            nv = ((ec - gram @ alpha) ** 2).mean(0)",
    ),
    "io_in_place": (
        "eaip_torch/atomic.py",
        '    tmp = _temp_beside(path, ".tmp")\n    try:\n        with open(tmp, "xb") as f:',
        '    tmp = path\n    try:\n        with open(tmp, "wb") as f:',
    ),
    "io_mode_0600": (
        "eaip_torch/atomic.py",
        "        os.chmod(tmp, 0o666 & ~umask)\n",
        "        os.chmod(tmp, 0o600)\n",  # a mkstemp-style temporary's mode, kept
    ),
    "io_temp_left": (
        "eaip_torch/atomic.py",
        "        os.replace(tmp, path)",
        "        __import__('shutil').copyfile(tmp, path)",
    ),
    "dmp_tau_spring": (
        "eaip_torch/dmp.py",
        "[-(tau**2) * alpha_y * beta_y, -tau * alpha_y]",
        "[-(tau) * alpha_y * beta_y, -tau * alpha_y]",
    ),
    "dmp_left_hold": (
        "eaip_torch/dmp.py",
        "u_avg[:-1] = 0.5 * (u[:-1] + u[1:])",
        "u_avg[:-1] = u[:-1]",
    ),
    "dmp_basis_no_x": (
        "eaip_torch/dmp.py",
        "return torch.softmax(logits, dim=-1) * x.unsqueeze(-1)",
        "return torch.softmax(logits, dim=-1)",
    ),
}
names = sys.argv[1:] or list(F)
tests = [
    "tests/test_reference_dmp.py",
    "tests/test_reference_dtw.py",
    "tests/test_reference_env.py",
    "tests/test_reference_eq14.py",
    "tests/test_io.py",
]
for name in names:
    path, a, b = F[name]
    p = root / path
    orig = p.read_text()
    assert orig.count(a) == 1, (name, orig.count(a))
    p.write_text(orig.replace(a, b))
    if name == "io_in_place":
        # the in-place writer has nothing to rename
        p.write_text(p.read_text().replace("        os.replace(tmp, path)\n", ""))
    try:
        out = subprocess.run(
            [
                str(root / ".venv/bin/python"),
                "-m",
                "pytest",
                "-q",
                "-p",
                "no:cacheprovider",
                *tests,
                "-rf",
            ],
            cwd=root,
            capture_output=True,
            text=True,
        ).stdout
    finally:
        p.write_text(orig)
    failed = sorted(set(re.findall(r"FAILED (\S+)", out)))
    print(f"== {name}: {len(failed)} failed")
    for f in failed:
        print("   ", f.split(" ")[0])
    sys.stdout.flush()
