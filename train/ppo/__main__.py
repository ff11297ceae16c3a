from train.ppo.trainer import main

raise SystemExit(main())
