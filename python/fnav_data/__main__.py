from fnav_data.cli import main

raise SystemExit(main())
