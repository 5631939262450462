from teleop_vf.cli import main

raise SystemExit(main())
