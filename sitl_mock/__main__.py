def main(argv=None):  # placeholder until the mock lands
    raise SystemExit("sitl-mock: not built yet")


if __name__ == "__main__":
    main()
