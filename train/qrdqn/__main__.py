from train.qrdqn.trainer import main

raise SystemExit(main())
