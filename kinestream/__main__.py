from kinestream.cli import main

main()
