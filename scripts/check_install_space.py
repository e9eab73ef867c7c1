"""Stop a fresh install early when the disk cannot hold it (``make install`` runs this before creating .venv).

A fresh .venv takes about 6.3 GiB (torch 2.14.1 is a CUDA build here, 5.5 GiB of it); a full disk otherwise shows
up as pip's "[Errno 28] No space left on device" halfway through the install.
"""

import shutil
import sys

NEED_MIB = 6656  # 6.5 GiB: the 6.3 GiB a fresh .venv measured with du, and some room


def main(folder: str = ".") -> int:
    free_mib = shutil.disk_usage(folder).free // 2**20
    if free_mib < NEED_MIB:
        print(f"tokenadapt install: {free_mib:,} MiB free where .venv goes, but the environment needs about "
              f"{NEED_MIB:,} MiB (torch's CUDA build alone is 5.5 GiB). Free some space (old clones and their .venv "
              "folders) and run it again.", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:]))
