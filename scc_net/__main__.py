from scc_net.cli.entry import main

raise SystemExit(main())
