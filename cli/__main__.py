from msapr.cli.app import main

main()
