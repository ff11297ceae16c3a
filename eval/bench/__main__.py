from eval.bench.ratios import main

raise SystemExit(main())
