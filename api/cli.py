"""The scanrig command line."""
def main() -> None:
    raise SystemExit("scanrig: not yet")
