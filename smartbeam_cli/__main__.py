from smartbeam_cli.cli import main

main()
