def main(argv=None):  # placeholder until the CLI lands
    raise SystemExit("gcs-ilc: not built yet")
