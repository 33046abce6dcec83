from lps.cli import main

raise SystemExit(main())
