from ppo_nerf.cli import main

raise SystemExit(main())
