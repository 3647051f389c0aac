from mbq.cli import main

main()
