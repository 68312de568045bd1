"""Shared by the mutant runners (mutants_*.py): apply each one-line bug alone, run the given tests,
name the first that fails, restore the file. Prints a markdown table; returns 1 if a mutant survives."""
import pathlib
import subprocess

ROOT = pathlib.Path(__file__).resolve().parents[1]


def run(mutants, timeout_s: float = 900) -> int:
    """`mutants`: (name, file, old text, new text, test paths); `old` must occur exactly once."""
    print("| bug | the test that fails |\n|---|---|")
    missed = 0
    for name, f, old, new, tests in mutants:
        p = ROOT / f
        src = p.read_text()
        assert src.count(old) == 1, (name, src.count(old))
        p.write_text(src.replace(old, new))
        try:
            r = subprocess.run([str(ROOT / ".venv/bin/pytest"), "-q", "-x", "-p", "no:cacheprovider", *tests],
                               cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)
        finally:
            p.write_text(src)
        failed = [ln.split(" - ")[0].replace("FAILED ", "") for ln in r.stdout.splitlines() if ln.startswith("FAILED")]
        missed += not failed
        print(f"| {name} | {failed[0] if failed else 'NOT CAUGHT'} |", flush=True)
    return 1 if missed else 0
