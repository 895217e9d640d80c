import sys

from .cli import main

if __name__ == "__main__":  # only when run (`python -m gspd`), never on an import
    sys.exit(main())
