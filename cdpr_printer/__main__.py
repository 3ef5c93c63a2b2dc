from cdpr_printer.cli.main import main

raise SystemExit(main())
