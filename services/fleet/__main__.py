from services.fleet.cli import main

raise SystemExit(main())
