"""Run the vsmatch CLI from a checkout: ``python cli.py pair img1 img2 --K K.txt``."""
from vsmatch.cli import main

if __name__ == "__main__":
    main()
