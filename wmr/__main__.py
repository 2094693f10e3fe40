from wmr.cli import main

raise SystemExit(main())
