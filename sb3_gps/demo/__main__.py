"""``python -m sb3_gps.demo``."""

from sb3_gps.demo.cli import main

main()
