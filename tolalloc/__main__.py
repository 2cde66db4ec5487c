from tolalloc.cli import main

main()
