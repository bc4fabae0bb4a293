"""Run both case studies (paper and auto configs) and write the Markdown reproduction table.

``python examples/reproduce_paper.py [--quick] [--out runs/reproduction.md]`` (same as ``isps-torch reproduce``).
"""

import argparse

from isps_torch.experiment.reproduce import reproduce

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small settings (minutes)")
    ap.add_argument("--out", default="runs/reproduction.md")
    args = ap.parse_args()
    print(reproduce(out=args.out, quick=args.quick))
