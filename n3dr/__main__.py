from n3dr.cli import main

raise SystemExit(main())
