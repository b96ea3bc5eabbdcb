from testbed.report import main

raise SystemExit(main())
