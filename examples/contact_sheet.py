"""Write a contact sheet of the simulated finger: embedded and label views at rest, in each
direction at half and full pressure, and one diagonal bend.

    python examples/contact_sheet.py --out out/contact_sheet
"""

from __future__ import annotations

import argparse

from softfinger_env.datagen.contact_sheet import make_contact_sheet


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="out/contact_sheet", help="folder for contact_sheet.png and poses.json")
    args = parser.parse_args()
    path = make_contact_sheet(args.out)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
