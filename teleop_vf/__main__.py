from teleop_vf.cli.main import main

raise SystemExit(main())
