from tracelab.cli.app import main

raise SystemExit(main())
