from fp_adapter.cli import main

raise SystemExit(main())
